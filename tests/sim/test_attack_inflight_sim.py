"""The simulator's in-flight replanning against an oracle of this file's own.

Random traffic on a small grid, zones announced during the run (overlapping, at one
step, over landing sites), deviations and lost links, leads from 1 to 10: what the
schedule says every drone flew is checked with the unit graph's conflict sets (no two
drones on conflicting resources at one step) and with shapely (from a zone's
announcement plus the lead, no flown chord meets it while it is active, but the way out
of a drone inside it at the announcement plus the lead).
"""

from __future__ import annotations

import dataclasses
from collections import defaultdict
from typing import Any

import numpy as np
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from shapely.geometry import LineString, Point, box

from skylanes.requests import GroupRequest
from skylanes.sim import InFlightOptions, PlannerOptions, StreamRequest, simulate
from skylanes.zones import blocked_resources
from tests.zones.helpers import grid, square

GRID = grid("grid:5x5:10")
XY = np.asarray(GRID.xyz, dtype=float)[:, :2]
N_E = GRID.n_edges
_PTR, _IDX = GRID.conflict_ptr, GRID.conflict_idx
CONF = [set(_IDX[_PTR[r] : _PTR[r + 1]].tolist()) for r in range(N_E + GRID.n_vertices)]
EDGE = {
    (int(u), int(v)): e for e, (u, v) in enumerate(zip(GRID.edge_src, GRID.edge_dst, strict=True))
}


def _uses(tr: Any) -> dict[int, int]:
    verts, ground = tr.vertices.tolist(), tr.ground_flags.tolist()
    out = {}
    for i in range(len(verts) - 1):
        if not ground[i]:
            u, v = verts[i], verts[i + 1]
            out[tr.t0 + i] = N_E + u if u == v else EDGE[u, v]
    return out


def oracle(flown: dict[str, Any], zones: list[Any], lead: int) -> None:
    at: dict[int, list[tuple[str, int]]] = defaultdict(list)
    for key, tr in flown.items():
        for t, r in _uses(tr).items():
            at[t].append((key, r))
    for t, uses in at.items():
        for i, (a, ra) in enumerate(uses):
            for b, rb in uses[i + 1 :]:
                if a.split("@")[0] != b.split("@")[0]:
                    assert rb not in CONF[ra], f"{a} and {b} conflict at step {t}"
    for zone in zones:
        poly = box(*zone_box[zone.id])
        hovers = set(blocked_resources(GRID, zone).vertices.tolist())
        first = zone.announce + lead
        inside: dict[str, set[int]] = defaultdict(set)  # a drone's steps inside, any stretch
        for key, tr in flown.items():
            for i, v in enumerate(tr.vertices.tolist()):
                if v in hovers:
                    inside[key.split("@")[0]].add(tr.t0 + i)
        for key, tr in flown.items():
            uses = _uses(tr)
            where = {tr.t0 + i: int(v) for i, v in enumerate(tr.vertices.tolist())}
            exempt, t = set(), first
            while t in inside[key.split("@")[0]]:  # inside at announce + lead: its way out
                exempt.add(t)
                t += 1
            for t, v in where.items():
                if t < first or t >= zone.end or t < zone.start or t not in uses or t in exempt:
                    continue
                nxt = where.get(t + 1, v)
                chord = Point(XY[v]) if nxt == v else LineString([XY[v], XY[nxt]])
                assert not chord.intersects(poly), f"{key} enters {zone.id} at step {t}"


zone_box: dict[str, tuple[float, float, float, float]] = {}


@settings(max_examples=30, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(
    seed=st.integers(0, 10_000),
    lead=st.sampled_from([1, 2, 3, 10]),
    boxes=st.lists(
        st.tuples(st.floats(-3, 38), st.floats(-3, 38), st.floats(4, 25), st.integers(2, 25)),
        min_size=1,
        max_size=3,
    ),
    same_step=st.booleans(),
    deviations=st.sampled_from([0.0, 0.3, 1.0]),
    comm_loss=st.sampled_from([0.0, 0.3]),
)
def test_random_runs_keep_separation_and_zones_by_the_oracle(
    seed: int,
    lead: int,
    boxes: list[tuple[float, float, float, int]],
    same_step: bool,
    deviations: float,
    comm_loss: float,
) -> None:
    rng = np.random.default_rng(seed)
    traffic = []
    for k in range(25):
        a, b = (int(v) for v in rng.choice(GRID.n_vertices, size=2, replace=False))
        arrival = float(rng.uniform(0, 20))
        req = GroupRequest(((a,), (b,)), int(np.ceil(arrival)), operation_id=f"op{k}")
        traffic.append(StreamRequest(k, arrival, req))
    zones = []
    for k, (x, y, size, drawn) in enumerate(boxes):
        at = boxes[0][3] if same_step else drawn
        zid = f"z{k}"
        zone_box[zid] = (x, y, x + size, y + size)
        z = square(zid, x, y, x + size, y + size)
        zones.append(dataclasses.replace(z, start=at, end=at + 30, announce=at))
    opts = InFlightOptions(lead=lead, deviations=deviations, comm_loss=comm_loss, seed=seed)
    result = simulate(GRID, traffic, PlannerOptions(), zones=zones, inflight=opts)
    oracle(result.trajectories, zones, lead)


def test_a_zone_over_every_landing_site_and_the_middle() -> None:
    traffic = [
        StreamRequest(k, float(k), GroupRequest(((a,), (b,)), k, operation_id=f"op{k}"))
        for k, (a, b) in enumerate([(0, 24), (4, 20), (20, 4), (24, 0), (2, 22), (10, 14)])
    ]
    zones = []
    for k, (x, y) in enumerate([(0, 0), (40, 0), (0, 40), (40, 40), (20, 20)]):
        zid = f"c{k}"
        zone_box[zid] = (x - 4, y - 4, x + 4, y + 4)
        z = square(zid, x - 4, y - 4, x + 4, y + 4)
        zones.append(dataclasses.replace(z, start=3, end=60, announce=3))
    result = simulate(
        GRID, traffic, PlannerOptions(), zones=zones, inflight=InFlightOptions(lead=1)
    )
    oracle(result.trajectories, zones, 1)
    assert result.inflight["disruption"]["affected"] > 0
