"""Operations as ASTM F3548 operational intents, in the field's own types (uas-standards)."""

from __future__ import annotations

import datetime as dt
import itertools
import math
from dataclasses import dataclass
from functools import lru_cache
from typing import TYPE_CHECKING, Any, Protocol

import numpy as np

from skylanes.errors import MapFormatError, ParameterError, ScheduleError
from skylanes.intents._envelope import MAX_SUBSTEPS, MAX_VERTICES, Envelope, envelope
from skylanes.intents._status import IntentState, IntentStatus, entity_id, intent_status

if TYPE_CHECKING:
    import pandas as pd
    from pyproj import Transformer
    from uas_standards.astm.f3548.v21.api import OperationalIntent, Time, Volume4D

    from skylanes.graph.unit import UnitGraph
    from skylanes.intents._envelope import EnvelopeVolume
    from skylanes.trajectory import Trajectory

__all__ = [
    "IntentConfig",
    "Operation",
    "ScheduledIntent",
    "intent_from_envelope",
    "operation_envelope",
    "operational_intent",
    "parse_instant",
    "schedule_intents",
]


class Operation(Protocol):
    """What an operational intent is made from: an operation id and its trajectory."""

    @property
    def operation_id(self) -> str:
        """The operation's id."""

    @property
    def trajectory(self) -> Trajectory:
        """Its trajectory."""


def parse_instant(value: object) -> dt.datetime:
    """An ISO 8601 instant as an aware datetime (UTC when it has no time zone).

    Raises
    ------
    ParameterError
        Not an ISO 8601 instant.

    Examples
    --------
    >>> parse_instant("2026-03-01T12:00:00").isoformat()
    '2026-03-01T12:00:00+00:00'
    """
    if isinstance(value, str):
        try:
            value = dt.datetime.fromisoformat(value.strip())
        except ValueError as exc:
            msg = f"{value!r} is not an ISO 8601 instant"
            raise ParameterError(msg) from exc
    if not isinstance(value, dt.datetime):
        msg = f"an instant must be a datetime or an ISO 8601 string, got {value!r}"
        raise ParameterError(msg)
    return value if value.tzinfo is not None else value.replace(tzinfo=dt.UTC)


@dataclass(frozen=True)
class IntentConfig:
    """How operations become operational intents: their clock, datum and publisher.

    Parameters
    ----------
    epoch
        The instant at which step 0 starts (UTC when it has no time zone).
    step_s
        The length of one step in seconds (``d / v_max``).
    altitude_offset_m
        The map's altitude offset: the WGS84 height (above the ellipsoid) of the flight
        graph's ``z = 0``. An altitude in an intent is ``z + altitude_offset_m``
        (docs/f3548.md says how to find it for a map).
    manager
        The USS that publishes the intents (F3548's ``manager``); it also names their
        entity ids.
    uss_base_url
        The base URL of this USS's F3548 USS-to-USS API, without a trailing ``/``.
    max_vertices
        The most polygon vertices one intent may have (F3548's limit by default).
    max_substeps
        The finest cut of the envelope in time, in pieces per step.
    crs
        The CRS of the graph's coordinates, for a graph that records none (a ``grid:``
        map); by default the graph's own.

    Raises
    ------
    ParameterError
        A step length that is not a positive number, an offset that is not finite, an
        empty manager, a base URL that is not ``http(s)://`` or ends in ``/``, or budgets
        out of range (see :func:`skylanes.intents.envelope`).
    """

    epoch: dt.datetime
    step_s: float = 1.0
    altitude_offset_m: float = 0.0
    manager: str = "skylanes"
    uss_base_url: str = "http://localhost:8000"
    max_vertices: int = MAX_VERTICES
    max_substeps: int = MAX_SUBSTEPS
    crs: str | None = None

    def __post_init__(self) -> None:
        object.__setattr__(self, "epoch", parse_instant(self.epoch))
        for name in ("step_s", "altitude_offset_m"):
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, int | float):
                msg = f"{name} must be a number, got {value!r}"
                raise ParameterError(msg)
            if not math.isfinite(value) or (name == "step_s" and value <= 0):
                msg = f"{name} must be a {'positive' if name == 'step_s' else 'finite'} number"
                raise ParameterError(msg)
        if not self.manager:
            msg = "the manager (the USS's name) must not be empty"
            raise ParameterError(msg)
        url = self.uss_base_url
        if not url.startswith(("http://", "https://")) or url.endswith("/"):
            msg = f"the USS base URL must be http(s)://... without a trailing '/', got {url!r}"
            raise ParameterError(msg)
        if isinstance(self.max_vertices, bool) or not isinstance(self.max_vertices, int):
            msg = f"max_vertices must be an integer, got {self.max_vertices!r}"
            raise ParameterError(msg)
        if not 16 <= self.max_vertices <= MAX_VERTICES:
            msg = f"max_vertices must be between 16 and {MAX_VERTICES:,} (F3548's limit)"
            raise ParameterError(msg)
        if isinstance(self.max_substeps, bool) or not isinstance(self.max_substeps, int):
            msg = f"max_substeps must be an integer, got {self.max_substeps!r}"
            raise ParameterError(msg)
        if self.max_substeps < 1:
            msg = f"max_substeps must be at least 1, got {self.max_substeps}"
            raise ParameterError(msg)

    def micros(self, step: float, *, round_up: bool) -> int:
        """Microseconds from the epoch to a (fractional) step, rounded up or down."""
        micros = step * self.step_s * 1e6
        return math.ceil(micros) if round_up else math.floor(micros)

    def instant(self, step: float, *, round_up: bool) -> dt.datetime:
        """The instant of a (fractional) step, rounded up or down to the microsecond."""
        return self.epoch + dt.timedelta(microseconds=self.micros(step, round_up=round_up))


@lru_cache(maxsize=32)
def _to_wgs84(crs: str) -> Transformer:
    from pyproj import Transformer

    return Transformer.from_crs(crs, "EPSG:4326", always_xy=True)


class _Clock:
    """The F3548 ``Time`` of the steps of one intent, each made once."""

    def __init__(self, config: IntentConfig) -> None:
        self.config = config
        self.made: dict[int, Time] = {}

    def __call__(self, step: float, *, round_up: bool) -> Time:
        from implicitdict import StringBasedDateTime
        from uas_standards.astm.f3548.v21.api import Time

        micros = self.config.micros(step, round_up=round_up)
        found = self.made.get(micros)
        if found is None:
            when = self.config.epoch + dt.timedelta(microseconds=micros)
            found = Time(value=StringBasedDateTime(when))
            self.made[micros] = found
        return found


def _lonlat(env: Envelope, crs: str) -> list[list[tuple[float, float]]]:
    """The outline of every volume in WGS84 degrees, to :data:`_DEGREE_DIGITS` places."""
    rings = [np.asarray(v.polygon.exterior.coords, dtype=np.float64)[:-1, :2] for v in env.volumes]
    xy = np.concatenate(rings)
    lon, lat = _to_wgs84(crs).transform(xy[:, 0], xy[:, 1])
    lon = np.round(np.asarray(lon, dtype=np.float64), _DEGREE_DIGITS)
    lat = np.round(np.asarray(lat, dtype=np.float64), _DEGREE_DIGITS)
    if not (np.isfinite(lon).all() and np.isfinite(lat).all()):
        msg = f"positions cannot be placed on the globe from the CRS {crs}"
        raise MapFormatError(msg)
    cuts = np.cumsum([r.shape[0] for r in rings])[:-1]
    pairs = list(zip(lon.tolist(), lat.tolist(), strict=True))
    bounds = [0, *cuts.tolist(), len(pairs)]
    return [pairs[a:b] for a, b in itertools.pairwise(bounds)]


_DEGREE_DIGITS = 8
"""Decimal places of the degrees: a vertex moves by at most 0.6 mm (well inside
:data:`skylanes.intents.TOLERANCE_M`)."""


def _volume4d(vol: EnvelopeVolume, outline: list[tuple[float, float]], clock: _Clock) -> Volume4D:
    from uas_standards.astm.f3548.v21 import api

    polygon = api.Polygon(vertices=[api.LatLngPoint(lng=x, lat=y) for x, y in outline])
    offset = float(clock.config.altitude_offset_m)
    return api.Volume4D(
        volume=api.Volume3D(
            outline_polygon=polygon,
            altitude_lower=api.Altitude(value=vol.z_low + offset),
            altitude_upper=api.Altitude(value=vol.z_high + offset),
        ),
        time_start=clock(vol.t_start, round_up=False),
        time_end=clock(vol.t_end, round_up=True),
    )


def intent_from_envelope(
    operation_id: str,
    env: Envelope,
    *,
    crs: str,
    config: IntentConfig,
    status: IntentStatus | None = None,
    priority: int = 0,
) -> OperationalIntent:
    """The operational intent whose volumes are ``env``.

    Parameters
    ----------
    operation_id
        The operation's id (named in the intent's entity id, :func:`entity_id`).
    env
        The envelope of its trajectory (:func:`skylanes.intents.envelope`).
    crs
        The projected CRS of the envelope's coordinates.
    config
        The clock, datum and publisher.
    status
        Version, OVN and state (:func:`intent_status`); by default the first version,
        Accepted.
    priority
        F3548's priority (a greater value is a higher priority).

    Returns
    -------
    uas_standards.astm.f3548.v21.api.OperationalIntent
        Accepted and Activated intents carry the envelope as their ``volumes``;
        Nonconforming ones carry it in both ``volumes`` and ``off_nominal_volumes`` (the
        trajectory being flown is where the drone is expected); Contingent ones only in
        ``off_nominal_volumes``, as F3548 requires.

    Raises
    ------
    NotFoundError
        The status is Ended (:class:`skylanes.errors.EndedIntentError`): F3548 removes an
        ended intent, and no body describes it.
    ParameterError
        A priority that is not a non-negative integer.
    """
    from uas_standards.astm.f3548.v21 import api

    from skylanes.errors import EndedIntentError

    if isinstance(priority, bool) or not isinstance(priority, int) or priority < 0:
        msg = f"the priority must be a non-negative integer, got {priority!r}"
        raise ParameterError(msg)
    eid = entity_id(operation_id, config.manager)
    status = status if status is not None else intent_status(eid, 0, IntentState.ACCEPTED)
    state = status.api_state
    if state is None:
        msg = f"operation {operation_id!r} has ended: F3548 keeps no intent of it"
        raise EndedIntentError(msg)
    clock = _Clock(config)
    volumes = [
        _volume4d(v, outline, clock)
        for v, outline in zip(env.volumes, _lonlat(env, crs), strict=True)
    ]
    nominal = [] if status.state is IntentState.CONTINGENT else volumes
    off_nominal = volumes if status.state in _OFF_NOMINAL else []
    reference = api.OperationalIntentReference(
        id=eid,
        manager=config.manager,
        uss_availability=api.UssAvailabilityState.Unknown,
        version=status.version,
        state=state,
        ovn=status.ovn,
        time_start=clock(min(v.t_start for v in env.volumes), round_up=False),
        time_end=clock(max(v.t_end for v in env.volumes), round_up=True),
        uss_base_url=config.uss_base_url,
        subscription_id=entity_id(f"subscription/{eid}", config.manager),
    )
    details = api.OperationalIntentDetails(
        volumes=nominal, off_nominal_volumes=off_nominal, priority=priority
    )
    return api.OperationalIntent(reference=reference, details=details)


_OFF_NOMINAL = (IntentState.NONCONFORMING, IntentState.CONTINGENT)


def _crs(unit: UnitGraph, config: IntentConfig) -> str:
    found = config.crs if config.crs is not None else unit.crs
    if found is None:
        msg = (
            f"{unit.source} has no geographic reference (CRS), and intents are in WGS84; "
            "give the CRS of its coordinates (IntentConfig.crs)"
        )
        raise MapFormatError(msg)
    return found


def operation_envelope(operation: Operation, unit: UnitGraph, config: IntentConfig) -> Envelope:
    """The envelope of an operation's trajectory on ``unit``, with margin ``d / 2``."""
    xyz = unit.xyz[operation.trajectory.vertices]
    return envelope(
        xyz,
        operation.trajectory.t0,
        unit.d / 2,
        max_vertices=config.max_vertices,
        max_substeps=config.max_substeps,
    )


def operational_intent(
    operation: Operation,
    unit: UnitGraph,
    config: IntentConfig,
    *,
    status: IntentStatus | None = None,
    priority: int = 0,
) -> OperationalIntent:
    """An operation as an ASTM F3548 operational intent.

    Parameters
    ----------
    operation
        An approved operation: anything with ``operation_id`` and ``trajectory``, such as a
        :class:`skylanes.plans.Plan`.
    unit
        The flight graph its trajectory is on (its ``d`` gives the margin, ``d / 2``).
    config
        The clock, datum and publisher.
    status
        Version, OVN and state (:func:`intent_status`); by default the first version,
        Accepted.
    priority
        F3548's priority.

    Returns
    -------
    uas_standards.astm.f3548.v21.api.OperationalIntent
        Its volumes contain every position of the trajectory, interpolated between the
        steps, with the margin ``d / 2`` to every side of the volume that holds that
        instant (:func:`intent_from_envelope` says which list holds them).

    Raises
    ------
    MapFormatError
        The graph has no CRS and the configuration gives none.
    NotFoundError
        The status is Ended.

    Examples
    --------
    >>> from skylanes.graph import build_unit_graph, load_map
    >>> from skylanes.plans import Plan
    >>> from skylanes.trajectory import Trajectory
    >>> unit = build_unit_graph(load_map("grid:2x2:20"), d=10)
    >>> config = IntentConfig("2026-03-01T12:00:00Z", crs="EPSG:32617")
    >>> intent = operational_intent(Plan("op1", Trajectory(4, [0, 2, 1])), unit, config)
    >>> intent.reference.state.value, intent.reference.version
    ('Accepted', 1)
    >>> intent.reference.time_start.value, intent.reference.time_end.value
    ('2026-03-01T12:00:04Z', '2026-03-01T12:00:06Z')
    """
    env = operation_envelope(operation, unit, config)
    return intent_from_envelope(
        operation.operation_id,
        env,
        crs=_crs(unit, config),
        config=config,
        status=status,
        priority=priority,
    )


@dataclass(frozen=True, eq=False)
class ScheduledIntent:
    """One operation of a schedule table as an intent, with its envelope's measures."""

    operation_id: str
    intent: OperationalIntent
    envelope: Envelope

    def to_dict(self) -> dict[str, Any]:
        """``{"operation_id": ..., "operational_intent": {"reference": ..., "details": ...}}``.

        Plain JSON types only (enumerations as their values).
        """
        import json

        return {
            "operation_id": self.operation_id,
            "operational_intent": json.loads(json.dumps(self.intent)),
        }


def schedule_intents(
    table: pd.DataFrame, *, d: float, crs: str, config: IntentConfig
) -> list[ScheduledIntent]:
    """Every operation of a schedule table as an operational intent, by operation id.

    Parameters
    ----------
    table
        A schedule table (:func:`skylanes.schedule.read_schedule`): the positions ``x, y,
        z`` at consecutive steps ``t`` of each operation.
    d
        The safety distance (the margin is ``d / 2``).
    crs
        The projected CRS of ``x, y``.
    config
        The clock, datum and publisher.

    Raises
    ------
    ScheduleError
        An operation whose steps are not consecutive or repeat.
    """
    out = []
    for op, group in table.groupby("operation_id", sort=True):
        rows = group.sort_values("t")
        t = rows["t"].to_numpy(dtype=np.int64)
        if (np.diff(t) != 1).any():
            msg = f"operation {op!r} has steps that are not consecutive in the schedule"
            raise ScheduleError(msg)
        xyz = rows[["x", "y", "z"]].to_numpy(dtype=np.float64)
        env = envelope(
            xyz,
            int(t[0]),
            d / 2,
            max_vertices=config.max_vertices,
            max_substeps=config.max_substeps,
        )
        intent = intent_from_envelope(str(op), env, crs=crs, config=config)
        out.append(ScheduledIntent(str(op), intent, env))
    return out
