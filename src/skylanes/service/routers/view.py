"""``/view`` and ``/v1/view``: the airspace viewer and the columns it reads.

The page is the one ``skylanes view`` writes, without data: it asks for a key and then
reads this USS. ``/v1/view/graph`` (public, like ``/v1/graph``) is the unit graph in the
map's projected coordinates; ``/v1/view/zones`` the zones in force with their outlines and
what they block; ``/v1/view/traffic`` the trajectories the caller may see in full, as
columns (base64 typed arrays, see :mod:`skylanes.viz.viewer`), with every version of
the caller's own operations that were replanned. The rest of the traffic the page shows
as ``/v1/airspace/occupancy`` counts it. The page listens to ``/v1/events`` to know
when to read the traffic again.
"""

from __future__ import annotations

from functools import cache
from typing import TYPE_CHECKING, Annotated, Any, Literal

import anyio.to_thread
import numpy as np
from fastapi import APIRouter, HTTPException, Query, Response, status
from fastapi.responses import HTMLResponse
from pydantic import BaseModel, Field

from skylanes.service import crud
from skylanes.service.deps import CallerDep, UssDep
from skylanes.service.schemas import Instant, Step
from skylanes.viz.viewer import (
    MARKS,
    NEVER,
    TrafficColumns,
    graph_payload,
    page_html,
    traffic_payload,
    zones_payload,
)

if TYPE_CHECKING:
    from collections.abc import Sequence

    import numpy.typing as npt

    from skylanes.graph import UnitGraph
    from skylanes.service.core import Actor, Uss
    from skylanes.service.db import OperationRow, VersionRow

__all__ = ["router"]

router = APIRouter(tags=["view"])

DEFAULT_WINDOW = 900
"""Steps from ``from`` that ``/v1/view/traffic`` covers unless told."""
MAX_VIEW_OPERATIONS = 20_000
"""Most operations in one traffic answer."""


class ViewGraphPublic(BaseModel):
    """The unit graph as columns: base64 little-endian typed arrays."""

    source: str
    crs: str | None
    d: float
    n_vertices: int
    n_edges: int
    origin: list[float] = Field(description="the map coordinates of the lower-left corner")
    size: list[float] = Field(description="width and height in metres")
    xy: str = Field(description="Float32 x, y of each vertex, relative to origin")
    z: str = Field(description="Float32 height of each vertex")
    pieces: str = Field(description="Int32 pairs of vertices: unit edges 2k and 2k + 1")
    piece_street: str = Field(description="Int32 street of each piece (as occupancy counts)")


class ViewZonePublic(BaseModel):
    """A zone in force, in the map's coordinates."""

    id: str
    reason: str
    start: int | None = Field(description="its first step (none: from the beginning)")
    end: int | None = Field(description="the first step after it (none: permanent)")
    announce: int | None
    rings: list[str] = Field(description="Float32 x, y of each ring of its outline")
    pieces: str = Field(description="Int32 pieces it blocks")
    hover: str = Field(description="Int32 vertices whose hover points it blocks")


class ViewZoneList(BaseModel):
    """Zones in force, in the order posted."""

    zones: list[ViewZonePublic]


class TrafficColumnsPublic(BaseModel):
    """Operations as columns, their steps joined one operation after another."""

    count: int
    ids: list[str]
    t0: str = Field(description="Int32 take-off step of each operation")
    lengths: str = Field(description="Int32 steps of each (landing included)")
    version: str = Field(description="Int32 version of each trajectory")
    marks: dict[str, str] = Field(description="Int32 step from which each is so marked")
    vertex_type: Literal["u16", "i32"]
    vertices: str = Field(description="the vertex of every step")
    airborne: str = Field(description="bits, least significant first: in the air then")
    info: dict[str, list[Any]] = Field(description="per operation, shown when selected")
    versions: dict[str, Any] | None = Field(
        description="every version of the caller's operations that have more than one "
        "(op: the index of its operation; version, outcome, since, t0, lengths, vertices, "
        "airborne as the operations'); none when there are none"
    )


class TrafficPublic(BaseModel):
    """The traffic the caller sees in full, and the clock to place it in time."""

    now: int = Field(description="the present step")
    epoch: str = Field(description="the instant step 0 starts")
    step_s: float = Field(description="seconds per step")
    caller: str
    role: str
    scope: Literal["own", "all"] = Field(
        description="own: the caller's operations; all: every operator's"
    )
    occupancy_interval: int = Field(description="the shortest occupancy interval it may ask")
    traffic: TrafficColumnsPublic


@cache
def _graph(unit: UnitGraph) -> dict[str, Any]:
    return graph_payload(unit)


@router.get("/view", response_class=HTMLResponse, summary="The airspace viewer (a web page)")
def view_page() -> HTMLResponse:
    """The viewer: asks for an API key, then reads this USS (no key needed for the page)."""
    return HTMLResponse(_page())


@cache
def _page() -> str:
    return page_html(None)


@router.get(
    "/v1/view/graph",
    response_model=ViewGraphPublic,
    summary="The unit graph as columns, in the map's coordinates",
)
def view_graph(uss: UssDep) -> Any:  # noqa: ANN401
    """The flight graph for the viewer (no key needed: it is public)."""
    return _graph(uss.unit)


@router.get("/v1/view/zones", response_model=ViewZoneList, summary="The zones, for the viewer")
def view_zones(uss: UssDep, _actor: CallerDep) -> Any:  # noqa: ANN401
    """Every zone in force: its window, outline and what it blocks, in map coordinates."""
    placed = uss.zones.placed()
    zones = [z for z, _ in placed]
    return {"zones": zones_payload(uss.unit, zones, blocked=[b for _, b in placed])}


@router.get(
    "/v1/view/traffic",
    response_model=TrafficPublic,
    responses={422: {"description": "a window backwards or too long"}},
    summary="Trajectories you may see in full, as columns",
)
async def view_traffic(
    uss: UssDep,
    actor: CallerDep,
    response: Response,
    from_: Annotated[
        Step | Instant | None, Query(alias="from", description="default: now")
    ] = None,
    to: Annotated[
        Step | Instant | None, Query(description=f"default: {DEFAULT_WINDOW} steps after 'from'")
    ] = None,
) -> Any:  # noqa: ANN401
    """Operations accepted or activated that fly in ``[from, to]``.

    An operator sees its own; an authority and an admin every operator's, with their
    versions and marks (an authority without other operators' ids or names: ``#1``,
    ``#2``, ... in this answer, as the privacy rule of the occupancy has it). Everybody
    sees the rest of the traffic as ``/v1/airspace/occupancy`` counts it.
    """
    now = uss.now_step()
    start = now if from_ is None else uss.to_step(from_, round_up=False)
    stop = start + DEFAULT_WINDOW if to is None else uss.to_step(to, round_up=False)
    if stop < start:
        raise HTTPException(status.HTTP_422_UNPROCESSABLE_CONTENT, "'to' is before 'from'")
    limit = uss.settings.max_occupancy_steps
    if stop - start + 1 > limit:
        msg = f"at most {limit} steps per query ({stop - start + 1} asked)"
        raise HTTPException(status.HTTP_422_UNPROCESSABLE_CONTENT, msg)
    response.headers["Cache-Control"] = "no-store"
    return await anyio.to_thread.run_sync(_traffic, uss, actor, (now, start, stop))


def _versions(
    stored: Sequence[VersionRow], rows: Sequence[OperationRow], now: int
) -> tuple[dict[str, npt.NDArray[np.int64]], dict[str, Any] | None]:
    """The marks of ``rows`` and the versions of those ``stored`` has (see TrafficColumns).

    A version's outcome (``rerouted``, ``diverted``, ``holding``) marks its operation
    from the version's ``since``; a ``nonconforming`` operation is marked from ``now``.
    """
    index = {r.id: k for k, r in enumerate(rows)}
    marks = {m: np.full(len(rows), NEVER, dtype=np.int64) for m in MARKS}
    for k, r in enumerate(rows):
        if r.state == "nonconforming":
            marks["nonconforming"][k] = now
    cols: dict[str, list[Any]] = {
        k: [] for k in ("op", "version", "outcome", "since", "t0", "lengths")
    }
    vertices: list[int] = []
    airborne: list[bool] = []
    for v in stored:
        k = index[v.operation_id]
        since = v.t0 if v.since is None else v.since
        if v.outcome in marks:
            marks[v.outcome][k] = min(int(marks[v.outcome][k]), since)
        cols["op"].append(k)
        cols["version"].append(v.version)
        cols["outcome"].append(v.outcome)
        cols["since"].append(since)
        cols["t0"].append(v.t0)
        cols["lengths"].append(len(v.vertices))
        vertices.extend(v.vertices)
        airborne.extend([not g for g in v.ground[: len(v.vertices) - 1]] + [False])
    if not cols["op"]:
        return marks, None
    return marks, {**cols, "vertices": vertices, "airborne": airborne}


def _traffic(uss: Uss, actor: Actor, window: tuple[int, int, int]) -> dict[str, Any]:
    now, start, stop = window
    uss.complete_landed()
    everyone = actor.sees_traffic
    with uss.session() as s:
        rows = crud.flying_between(
            s,
            operator_id=None if everyone else actor.id,
            first=start,
            last=stop,
            limit=MAX_VIEW_OPERATIONS,
        )
        names = uss.operator_names() if everyone else {actor.id: actor.name}
        ids: list[str] = []
        operators: list[str | None] = []
        for i, row in enumerate(rows, start=1):
            mine = row.operator_id == actor.id
            if mine or actor.is_admin:
                ids.append(row.id)
                operators.append(names.get(row.operator_id, "?"))
            else:
                ids.append(f"#{i}")
                operators.append(None)
        lengths = [len(r.vertices) for r in rows]
        vertices = np.fromiter(
            (v for r in rows for v in r.vertices), dtype=np.int64, count=sum(lengths)
        )
        airborne = np.zeros(vertices.size, dtype=bool)
        at = 0
        for r, n in zip(rows, lengths, strict=True):
            airborne[at : at + n - 1] = ~np.asarray(r.ground, dtype=bool)[: n - 1]
            at += n
        shown = [r for r in rows if everyone or r.operator_id == actor.id]
        replanned = [r.id for r in shown if (r.trajectory_version or 1) > 1]
        marks, versions = _versions(crud.stored_versions(s, operation_ids=replanned), rows, now)
        columns = TrafficColumns(
            ids,
            [r.t0 for r in rows],
            lengths,
            vertices,
            airborne,
            version=[r.trajectory_version or 1 for r in rows],
            marks=marks,
            versions=versions,
            info={
                "operator": operators,
                "kind": [r.kind for r in rows],
                "state": [r.state for r in rows],
                "zones_crossed": [", ".join(uss.zones.affecting(r.id)) or None for r in rows],
            },
        )
        traffic = traffic_payload(uss.unit, columns)
    least = uss.settings.occupancy_min_interval
    return {
        "now": now,
        "epoch": uss.step_time(0),
        "step_s": uss.settings.step_seconds,
        "caller": actor.name,
        "role": actor.role,
        "scope": "all" if everyone else "own",
        "occupancy_interval": 1 if everyone else least,
        "traffic": traffic,
    }
