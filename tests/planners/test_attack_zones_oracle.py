"""Zones against an oracle of the test's own, written from docs/model.md section 9.

The oracle does not use the project's blocking: it draws each zone in the local metres of
a small graph (the zone itself is then given to skylanes in WGS84), and decides with
shapely, resource by resource, whether the zone blocks it: a directed unit edge when the
distance between its chord and the shape is at most the margin and its height range meets
the band (both closed), a hover point when its vertex is. Each plan a planner makes is then
checked against that, step by step, for the zones in force when it was planned; rejections
for zones are checked to name zones whose lifting lets an exact search through, and the
plain and compiled airspaces, fed the same random sequence of zones, removals and plans,
must agree with the oracle on every resource and step.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import pytest
import shapely
from hypothesis import event, example, given, settings
from hypothesis import strategies as st
from shapely.geometry import LineString, Point, Polygon

from skylanes.airspace import Airspace, CompiledAirspace
from skylanes.planners import (
    baseline_plan,
    brute_force_plan,
    fast_plan,
    utm_compute_path,
    validate_path,
)
from skylanes.plans import Plan, RejectionReason
from skylanes.requests import Deadline, GroupRequest
from skylanes.schedule import schedule_table
from skylanes.sim import PlannerOptions, StreamRequest, simulate
from skylanes.sim.outputs import verify_result
from skylanes.trajectory import Trajectory
from skylanes.verify import check_separation, zone_incursions
from skylanes.zones import Zone, blocked_resources
from skylanes.zones._blocking import TOLERANCE_M
from tests.nojit import examples
from tests.zones.helpers import LOCAL, grid, lonlat, two_layers

GRID = grid("grid:4x4:10")  # 0..30 m both ways
LAYERS = two_layers()  # 3x3 at z = 0 and z = 50, joined by vertical segments
GRAPHS = {"grid": GRID, "layers": LAYERS}
H = 24
SLACK = 5e-7  # between the rounding of a WGS84 round trip (1e-9) and the docs' 1e-6


# -- the oracle ----------------------------------------------------------------------------
@dataclass(frozen=True)
class Drawn:
    """A zone drawn in local metres: the oracle's shape, and the Zone given to skylanes."""

    zone: Zone
    shape: Polygon | None
    center: tuple[float, float] | None
    radius: float

    def distance(self, geom) -> float:
        if self.shape is not None:
            return float(shapely.distance(self.shape, geom))
        assert self.center is not None
        return max(0.0, float(Point(self.center).distance(geom)) - self.radius)


def _drawn(zone_id: str, spec: tuple, **fields) -> Drawn:
    kind = spec[0]
    if kind == "box":
        _, x0, y0, x1, y1 = spec
        xs, ys = [x0, x1, x1, x0, x0], [y0, y0, y1, y1, y0]
    elif kind == "tri":
        _, x0, y0, x1, y1 = spec
        xs, ys = [x0, x1, x0, x0], [y0, y0, y1, y0]
    else:
        _, cx, cy, r = spec
        lon, lat = lonlat([cx], [cy])[0].tolist()
        return Drawn(Zone.circle(zone_id, (lon, lat), r, **fields), None, (cx, cy), r)
    ring = lonlat(xs, ys).tolist()
    return Drawn(
        Zone.from_polygon(zone_id, [ring], **fields),
        Polygon(list(zip(xs, ys, strict=True))),
        None,
        0.0,
    )


def oracle_blocked(unit, drawn: Drawn, slack: float = SLACK) -> set[int]:
    """Resources the zone blocks, by the model's words, one resource at a time (those
    within ``margin + slack`` of the shape)."""
    z = drawn.zone
    xyz = unit.xyz
    out = set()
    for e in range(unit.n_edges):
        a, b = int(unit.edge_src[e]), int(unit.edge_dst[e])
        pa, pb = xyz[a], xyz[b]
        chord = Point(pa[:2]) if np.allclose(pa[:2], pb[:2]) else LineString([pa[:2], pb[:2]])
        lo, hi = min(pa[2], pb[2]), max(pa[2], pb[2])
        if drawn.distance(chord) <= z.margin_m + slack and hi >= z.lower_m and lo <= z.upper_m:
            out.add(e)
    for v in range(unit.n_vertices):
        p = xyz[v]
        if drawn.distance(Point(p[:2])) <= z.margin_m + slack and z.lower_m <= p[2] <= z.upper_m:
            out.add(unit.n_edges + v)
    return out


def active(zone: Zone, t: int) -> bool:
    return (zone.start is None or zone.start <= t) and (zone.end is None or t < zone.end)


def used(unit, tr: Trajectory, hover: str) -> list[tuple[int, int]]:
    """(step, resource) of a trajectory, from the model's section 4."""
    v, ground = tr.vertices.tolist(), tr.ground_flags.tolist()
    out = []
    for i in range(len(v) - 1):
        if ground[i]:
            continue
        if v[i] == v[i + 1]:
            if hover == "reserved":
                out.append((tr.t0 + i, unit.n_edges + v[i]))
            continue
        out.append((tr.t0 + i, int(unit.find_edge(v[i], v[i + 1]))))
    return out


# -- drawing zones -------------------------------------------------------------------------
# coordinates that land on grid lines, half-way between them, and anywhere
_coord = st.one_of(
    st.sampled_from([-5.0, 0.0, 5.0, 10.0, 15.0, 20.0, 30.0, 35.0]), st.floats(-5, 35)
)
_margin = st.one_of(st.sampled_from([0.0, 1.0, 2.5, 5.0, 10.0]), st.floats(0, 8))
_height = st.sampled_from([-10.0, 0.0, 10.0, 20.0, 25.0, 50.0, 60.0])


@st.composite
def shapes(draw):
    kind = draw(st.sampled_from(["box", "tri", "circle"]))
    if kind == "circle":
        r = draw(st.one_of(st.sampled_from([0.5, 5.0, 10.0]), st.floats(0.5, 15)))
        return ("circle", draw(_coord), draw(_coord), r)
    x0, y0 = draw(_coord), draw(_coord)
    w = draw(st.one_of(st.sampled_from([2.0, 5.0, 10.0, 20.0]), st.floats(1, 30)))
    h = draw(st.one_of(st.sampled_from([2.0, 5.0, 10.0, 20.0]), st.floats(1, 30)))
    return (kind, x0, y0, x0 + w, y0 + h)


@st.composite
def drawn_zones(draw, zone_id: str, *, windows: bool = True, now: int = 0):
    lower, upper = sorted(draw(st.lists(_height, min_size=2, max_size=2, unique=True)))
    fields: dict = {"margin_m": draw(_margin), "lower_m": lower, "upper_m": upper}
    if windows:
        start = draw(st.one_of(st.none(), st.integers(now, now + 12)))
        length = draw(st.one_of(st.none(), st.sampled_from([1, 2]), st.integers(1, 20)))
        fields["start"] = start
        fields["end"] = None if length is None else (start or 0) + length
    return _drawn(zone_id, draw(shapes()), **fields)


@settings(max_examples=examples(200, 20), deadline=None)
@given(st.sampled_from(sorted(GRAPHS)), drawn_zones("z", windows=False))
@example(
    "grid",
    _drawn("edge", ("box", -5.0, 1e-6, 0.0, 2.0), margin_m=0.0, lower_m=-10.0, upper_m=10.0),
)
def test_blocked_resources_are_the_models_own(graph, drawn):
    """Grid lines touched exactly, margins that just reach a piece, bands that end at a
    layer's height or a vertical piece's cut point: what skylanes blocks is what the
    model's words block, computed here piece by piece with shapely. Within the blocking's
    documented tolerance beyond the margin (``TOLERANCE_M``) a resource may be blocked
    too: conservative, never less."""
    unit = GRAPHS[graph]
    got = set(blocked_resources(unit, drawn.zone).resources.tolist())
    must = oracle_blocked(unit, drawn)
    may = oracle_blocked(unit, drawn, slack=TOLERANCE_M + SLACK)
    assert must <= got <= may, (sorted(got - must), sorted(must - got), sorted(got - may))


def test_a_margin_that_just_touches_and_a_band_that_just_touches_block():
    """Hand-made boundaries: a box 2 m off the grid line x = 10 with a margin of 2 m,
    and a band [50, 60] over the upper layer only (its pieces' height is 50 exactly)."""
    touch = _drawn("touch", ("box", 12.0, 12.0, 18.0, 18.0), margin_m=2.0)
    b = set(blocked_resources(GRID, touch.zone).resources.tolist())
    e = int(
        GRID.find_edge(
            int(np.flatnonzero((GRID.xyz[:, :2] == (10, 10)).all(1))[0]),
            int(np.flatnonzero((GRID.xyz[:, :2] == (10, 20)).all(1))[0]),
        )
    )
    assert e in b
    assert b == oracle_blocked(GRID, touch)
    short = _drawn("short", ("box", 12.0, 12.0, 18.0, 18.0), margin_m=2.0 - 1e-3)
    assert e not in set(blocked_resources(GRID, short.zone).resources.tolist())
    top = _drawn("top", ("box", -5.0, -5.0, 25.0, 25.0), lower_m=50.0, upper_m=60.0)
    got = blocked_resources(LAYERS, top.zone)
    assert set(got.resources.tolist()) == oracle_blocked(LAYERS, top)
    assert (LAYERS.xyz[got.vertices, 2] == 50.0).all() and got.vertices.size == 9


# -- planning among random zones -----------------------------------------------------------
PLANNERS = ["fast", "fast-greedy", "reference", "ref-plain", "baseline", "brute"]


def _request(draw, unit, k: int) -> GroupRequest:
    n = unit.n_vertices
    groups = [(draw(st.integers(0, n - 1)),)]
    groups += [
        tuple(sorted(set(draw(st.lists(st.integers(0, n - 1), min_size=1, max_size=3)))))
        for _ in range(draw(st.integers(1, 2)))
    ]
    t_s = draw(st.integers(0, 8))
    cons = ()
    if draw(st.booleans()):
        cons = (Deadline(len(groups) - 1, t_s + draw(st.integers(2, H - 8))),)
    return GroupRequest(tuple(groups), t_s, cons, operation_id=f"r{k}", horizon=H)


def _plan(name: str, air: Airspace, plain: Airspace, req: GroupRequest):
    """Plan with ``name``; an approved plan is allocated on both airspaces."""
    if name == "brute":
        found = brute_force_plan(air, req, max_steps=H)
        if found.trajectory is None:
            return found
        answer = Plan(req.operation_id, found.trajectory, found.visits)
    elif name.startswith("fast"):
        assert isinstance(air, CompiledAirspace)
        answer = fast_plan(air, req, clocks="greedy" if name == "fast-greedy" else "certified")
    elif name == "baseline":
        answer = baseline_plan(air, req)
    else:
        answer = utm_compute_path(plain if name == "ref-plain" else air, req)
    if isinstance(answer, Plan):
        assert validate_path(air, req.operation_id, answer.trajectory, allocate=True).approved
        assert validate_path(plain, req.operation_id, answer.trajectory, allocate=True).approved
    return answer


def _lifted_brute(air: Airspace, req: GroupRequest, ids) -> int | None:
    lifted = air.copy()
    for z in ids:
        lifted.remove_zone(z)
    return brute_force_plan(lifted, req, max_steps=H).arrival


@pytest.mark.nojit
@settings(max_examples=examples(40, 4), deadline=None)
@given(st.sampled_from(sorted(GRAPHS)), st.sampled_from(["reserved", "free"]), st.data())
def test_random_zones_and_plans_against_the_oracle(graph, hover, data):
    """A random sequence of zone additions (one-step windows, windows from now, permanent,
    overlapping), removals and plans by every planner. Every plan keeps out of the oracle's
    blocked resources at their blocked steps for the zones in force when it was planned;
    no two plans conflict and none enters a zone known before it (verify.py, the second
    check); a rejection for zones names zones in force, lifting which lets the exact
    search through; an exact planner's other rejections stand with every zone lifted;
    both airspaces agree with the oracle on availability throughout."""
    draw = data.draw
    unit = GRAPHS[graph]
    air, plain = CompiledAirspace(unit, hover=hover), Airspace(unit, hover=hover)
    in_force: dict[str, tuple[Drawn, set[int]]] = {}
    plans: dict[str, tuple[Trajectory, list[str]]] = {}
    for k in range(draw(st.integers(3, 12))):
        action = draw(st.sampled_from(["zone", "zone", "remove", "plan", "plan", "plan"]))
        if action == "zone":
            d = draw(drawn_zones(f"z{k}"))
            air.add_zone(d.zone)
            plain.add_zone(d.zone)
            in_force[d.zone.id] = (d, oracle_blocked(unit, d))
            continue
        if action == "remove":
            if in_force:
                zid = draw(st.sampled_from(sorted(in_force)))
                air.remove_zone(zid)
                plain.remove_zone(zid)
                del in_force[zid]
            continue
        name = draw(st.sampled_from(PLANNERS))
        req = _request(draw, unit, k)
        answer = _plan(name, air, plain, req)
        event(f"{name}: {getattr(getattr(answer, 'reason', None), 'value', 'planned')}")
        if isinstance(answer, Plan):
            for t, r in used(unit, answer.trajectory, hover):
                hit = [z for z, (d, b) in in_force.items() if r in b and active(d.zone, t)]
                assert not hit, (name, req, t, r, hit)
            plans[req.operation_id] = (answer.trajectory, sorted(in_force))
            continue
        if name == "brute":
            if not answer.zones:
                assert _lifted_brute(air, req, list(in_force)) is None
            else:
                assert _lifted_brute(air, req, answer.zones) is not None
            continue
        if answer.reason is RejectionReason.ZONE:
            assert answer.zones and set(answer.zones) <= set(in_force), answer
            if "waypoint group" not in answer.message:
                # the zone-free plan fits once the named zones are lifted
                assert _lifted_brute(air, req, answer.zones) is not None, (name, answer)
        elif name == "fast" and "waypoint group" not in answer.message:
            # an exact search's other rejections: no plan even with every zone lifted
            assert _lifted_brute(air, req, list(in_force)) is None, (name, answer)
    # the two airspaces and the oracle, resource by resource and step by step
    flights = air.copy()
    for z in list(in_force):
        flights.remove_zone(z)
    for t in range(45):
        for r in range(unit.n_resources):
            zoned = any(r in b and active(d.zone, t) for d, b in in_force.values())
            want = flights.available(r, t) and not zoned
            if hover == "free" and r >= unit.n_edges:
                want = True  # hover points are never checked under free (model section 3)
            assert air.available(r, t) == plain.available(r, t) == want, (r, t)
            assert air.available(r, t, zones=False) == flights.available(r, t)
    # the second check: separation, and no incursion into a zone known before a plan
    if plans:
        table = schedule_table(unit, {op: tr for op, (tr, _) in plans.items()})
        if hover == "reserved":
            assert check_separation(table, d=10.0).violations == 0
        for op, (_, known) in plans.items():
            zs = [in_force[z][0].zone for z in known if z in in_force]
            if zs and hover == "reserved":
                rep = zone_incursions(table[table.operation_id == op], zs, crs=LOCAL)
                assert rep.zone_incursions == 0, (op, rep)


# -- the simulator: zones announced along the way, one worker and two ----------------------
SIM_GRID = grid("grid:5x5:10")


@st.composite
def sim_instances(draw):
    n = SIM_GRID.n_vertices
    stream = []
    for i in range(draw(st.integers(4, 16))):
        arrival = draw(st.floats(0, 20))
        t_s = int(arrival) + draw(st.integers(0, 3))
        a, b = draw(st.integers(0, n - 1)), draw(st.integers(0, n - 1))
        cons = (Deadline(1, t_s + draw(st.integers(4, 16))),) if draw(st.booleans()) else ()
        req = GroupRequest(((a,), (b,)), t_s, cons, operation_id=f"q{i}", horizon=30)
        stream.append(StreamRequest(i, arrival, req))
    stream.sort(key=lambda s: s.arrival_s)
    zones = []
    for k in range(draw(st.integers(1, 4))):
        announce = draw(st.one_of(st.none(), st.integers(0, 15)))
        start = draw(st.one_of(st.none(), st.integers(0, 20))) if announce is None else None
        if announce is not None:
            start = announce + draw(st.integers(0, 5))
        length = draw(st.one_of(st.none(), st.integers(1, 15)))
        d = _drawn(
            f"s{k}",
            draw(shapes()),
            margin_m=draw(_margin),
            start=start,
            end=None if length is None else (start or 0) + length,
            announce=announce,
        )
        zones.append(d)
    return stream, zones


@settings(max_examples=examples(20, 3), deadline=None)
@given(sim_instances())
def test_simulate_with_zones_announced_along_the_way(inst):
    """Zones announced after some flights were approved: plans made after an announcement
    keep out of the zone (the oracle), the flights approved before keep their plans and
    their steps in it are the summary's ``zone_incursions`` (every clear crossing of the
    oracle's resources counted, none outside its conservative blocking); two workers
    give the sequential run's decisions and reasons."""
    stream, drawn = inst
    zones = [d.zone for d in drawn]
    runs = {}
    for workers in (1, 2):
        opts = PlannerOptions(planner="fast", hover="reserved", workers=workers)
        runs[workers] = simulate(SIM_GRID, stream, opts, zones=zones)
    res = runs[1]
    planned_at = {s.request.operation_id: int(s.arrival_s) for s in stream}

    def crossings(slack: float) -> set[tuple[str, int, str]]:
        blocked = [(d.zone, oracle_blocked(SIM_GRID, d, slack)) for d in drawn]
        out = set()
        for op, tr in res.trajectories.items():
            for t, r in used(SIM_GRID, tr, "reserved"):
                for z, b in blocked:
                    if r in b and active(z, t):
                        known = z.announce is None or z.announce <= planned_at[op]
                        assert not known, (op, t, r, z.id)
                        out.add((op, t, z.id))
        return out

    # within the oracle's conservative blocking, and every clear crossing counted (a
    # chord that only touches the shape is a matter of rounding for the exact check)
    loose, sure = crossings(SLACK), crossings(-1e-5)
    table = schedule_table(SIM_GRID, res.trajectories)
    rep = zone_incursions(table, zones, crs=LOCAL, max_examples=10**6)
    # (one example per operation and step, naming one of the zones it is in)
    found = {(x["operation"], int(x["t"])) for x in rep.examples}
    event(f"incursions: {bool(found)}")
    sure_pairs, loose_pairs = {(o, t) for o, t, _ in sure}, {(o, t) for o, t, _ in loose}
    assert sure_pairs <= found <= loose_pairs, (sure, found, loose)
    assert {(x["operation"], int(x["t"]), x["zone"]) for x in rep.examples} <= loose
    assert verify_result(SIM_GRID, res)["zone_incursions"] == rep.zone_incursions == len(found)
    one = runs[1].records.set_index("operation_id")
    two = runs[2].records.set_index("operation_id")
    for s in stream:  # in arrival order, until the two runs' plans part (ties)
        op = s.request.operation_id
        cols = ["admitted", "reason", "rejection_zones"]
        assert one.loc[op, cols].fillna("").tolist() == two.loc[op, cols].fillna("").tolist(), op
        a, b = runs[1].trajectories.get(op), runs[2].trajectories.get(op)
        if (a is None) != (b is None) or (a is not None and a != b):
            break


@pytest.mark.parametrize("seed", range(3))
def test_hundreds_of_zones_added_removed_and_time_moving_on(seed):
    """300 zones of a few resources each (many on the same resources, windows of one step,
    from now, permanent), a third of them removed again at random, time moved on between
    changes, a flight in between: both twins' availability is the oracle's throughout."""
    from skylanes.zones import Blocked

    rng = np.random.default_rng(seed)
    unit = GRID
    air, plain = CompiledAirspace(unit), Airspace(unit)
    tr = Trajectory(2, [0, 1, 2, 3, 3, 2])
    assert validate_path(air, "f", tr, allocate=True).approved
    assert validate_path(plain, "f", tr, allocate=True).approved
    held: dict[str, tuple[set[int], int | None, int | None]] = {}
    now = 0
    for k in range(300):
        if k % 50 == 49:
            now += int(rng.integers(0, 3))
            air.advance(now)
            plain.advance(now)
        if held and rng.random() < 0.35:
            zid = str(rng.choice(sorted(held)))
            air.remove_zone(zid)
            plain.remove_zone(zid)
            del held[zid]
            continue
        res = np.unique(rng.integers(0, unit.n_resources, size=int(rng.integers(1, 4))))
        edges, hovers = res[res < unit.n_edges], res[res >= unit.n_edges] - unit.n_edges
        start = None if rng.random() < 0.2 else now + int(rng.integers(-2, 10))
        end = None if rng.random() < 0.3 else (start or 0) + int(rng.choice([1, 1, 2, 7]))
        if end is not None and end <= max(start or 0, 0):
            end = max(start or 0, 0) + 1
        b = Blocked(f"b{k}", edges.astype(np.int64), hovers.astype(np.int64), unit.n_edges)
        air.add_zone(b, start=start, end=end)
        plain.add_zone(b, start=start, end=end)
        held[b.zone_id] = (set(res.tolist()), start, end)
    used_now = {(t, r) for t, r in used(unit, tr, "reserved")}
    for t in range(now, now + 25):
        for r in range(unit.n_resources):
            conf = unit.conflict_idx[unit.conflict_ptr[r] : unit.conflict_ptr[r + 1]].tolist()
            free = not any((t, c) in used_now for c in conf)
            zoned = any(
                r in s and (a is None or a <= t) and (e is None or t < e)
                for s, a, e in held.values()
            )
            assert air.available(r, t) == plain.available(r, t) == (free and not zoned), (r, t)
            assert air.available(r, t, zones=False) == free
