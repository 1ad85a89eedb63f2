"""A USS database already holding many operations, for the benchmarks of a full airspace.

:func:`prefill` plans a seeded stream of waypoint-group requests in this process, with the
planner and options the service uses by default (fast, ``skylanes`` semantics, greedy
clocks, a 3,600-step horizon), allocating each approved plan, and stores the approved
operations as the service stores them. A server started on the database afterwards
rebuilds its airspace from them, as after a restart. In-process planning spares the
machine the HTTP round trips of ten thousand requests; the stored rows are the same as
the service's own.
"""

from __future__ import annotations

import json
import time
import uuid
from typing import TYPE_CHECKING, Any

import numpy as np

from skylanes.airspace import CompiledAirspace
from skylanes.planners.fast import fast_plan
from skylanes.requests import GroupRequest, MaxFlight
from skylanes.service import ServiceSettings, crud
from skylanes.service._startup import check_meta
from skylanes.service._time import StepClock, utcnow
from skylanes.service.db import make_engine, make_sessionmaker
from skylanes.sim.workload import WorkloadConfig, generate_requests

if TYPE_CHECKING:
    from pathlib import Path


def request_bodies(
    unit: Any, n: int, groups: int, seed: int, now: int, lead: int = 60
) -> list[dict[str, Any]]:
    """``n`` request bodies of the simulator's workload, departing over the hour after ``lead``."""
    cfg = WorkloadConfig(
        rate=10.0, duration=n / 10.0 * 1.5, groups=groups, group_size=4, seed=seed
    )
    stream = generate_requests(unit, cfg)[:n]
    rng = np.random.default_rng(seed)
    out = []
    for s in stream:
        r = s.request
        cons = [
            {"type": "max_flight", "start": c.start, "end": c.end, "steps": c.steps}
            for c in r.constraints
        ]
        dep = now + lead + int(rng.integers(0, 3600))
        out.append(
            {
                "waypoint_groups": [list(g) for g in r.groups],
                "earliest_departure": dep,
                "constraints": cons,
            }
        )
    return out


def prefill(
    db_url: str, unit: Any, graph: Path, n: int, *, groups: int = 3, seed: int = 1, lead: int = 60
) -> dict[str, Any]:
    """Plan ``n`` requests and store the approved ones in ``db_url`` (a new database).

    The database gets the epoch and fingerprint the service would give it, served with
    ``graph`` and the default settings. Returns what was stored and how long it took.
    """
    settings = ServiceSettings(map=str(graph), db_url=db_url)
    engine = make_engine(db_url)
    sessions = make_sessionmaker(engine)
    t0 = time.perf_counter()
    try:
        epoch = check_meta(sessions, unit, settings, utcnow)
        now = StepClock(epoch, settings.step_seconds, utcnow).now_step()
        with sessions() as s:
            operator, _ = crud.create_operator(s, name="prefill")
        air = CompiledAirspace(unit, hover=settings.hover, now=now)
        rows: list[dict[str, Any]] = []
        for body in request_bodies(unit, n, groups, seed, now, lead):
            op = str(uuid.uuid4())
            cons = tuple(MaxFlight(c["start"], c["end"], c["steps"]) for c in body["constraints"])
            request = GroupRequest(
                tuple(tuple(g) for g in body["waypoint_groups"]),
                body["earliest_departure"],
                cons,
                operation_id=op,
            )
            plan = fast_plan(
                air,
                request,
                semantics=settings.semantics,
                clocks=settings.clocks,
                default_horizon=settings.default_horizon_steps,
                allocate=True,
            )
            if not plan.approved:
                continue
            tr = plan.trajectory  # type: ignore[union-attr]
            visits = [
                {"group": v.group, "vertex": v.vertex, "arrival": v.arrival}
                | {"departure": v.departure}
                for v in plan.visits  # type: ignore[union-attr]
            ]
            route = crud.Route(
                tr.t0, tr.vertices.tolist(), tr.ground_flags.astype(int).tolist(), visits
            )
            rows.append(
                crud.operation_values(
                    operation_id=op,
                    operator_id=operator.id,
                    kind="groups",
                    route=route,
                    request=json.loads(json.dumps(body)),
                )
            )
        with sessions() as s:
            for i in range(0, len(rows), 1000):
                crud.insert_operations(s, rows=rows[i : i + 1000])
    finally:
        engine.dispose()
    return {
        "requests": n,
        "stored": len(rows),
        "seconds": round(time.perf_counter() - t0, 1),
        "departures": [now + lead, now + lead + 3600],
    }
